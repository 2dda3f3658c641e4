"""Posterior of σa, σs, g (and the source radiance L) by affine-invariant ensemble MCMC.

Sampler: emcee (Foreman-Mackey, Hogg, Lang & Goodman, PASP 125, 306, 2013; the stretch
move of Goodman & Weare 2010), one ensemble per channel (the channels share no
parameter), its log-probability evaluated for all walkers at once (``vectorize=True``:
one jitted, vmapped call per step).

Parameters and priors, per channel, x = (σa, σs, g, log L, κ):
    σa, σs  uniform on [0, ∞) (1/mm);  g  uniform on (−1, 1);
    log L   Gaussian, from the reference's bulb flux (fit.problem);
    κ       Gaussian N(0, problem.kappa_std²), the log ratio of the glow's extinction to σt.
Likelihood: the Gaussian of the least-squares fit, with its weights (stated variance,
model-error floor and any excess noise), the data part scaled by max(1, χ²_red) as the
Laplace covariance is, so that both answers are comparable.

The model is measurement = exp(−σt ℓ)·reference + σs·L·Ĝ(σt e^κ, g). The attenuation and
the linear factors are exact in the sampler; Ĝ, the renderer's part, is replaced by its
second-order Taylor expansion in (σt e^κ, g) about the least-squares point — the posterior
is a few per cent wide in σt and a few thousandths in g, where the third-order term is
~10⁻⁴ of the glow — so that a step costs microseconds per pixel instead of a render.
The expansion is checked after sampling: the exact log-likelihood at posterior draws is
compared with the surrogate's, and a difference above 0.5 is a warning.

Burn-in and thinning come from the integrated autocorrelation time τ (emcee's
estimator): the first 2 max τ steps are dropped, the rest thinned by max(1, min τ / 2);
fewer than 50 τ steps, or an acceptance fraction outside [0.15, 0.75], is a warning.
Chains are written to an HDF5 file (emcee.backends.HDFBackend's layout), one group per
channel, so a run that was interrupted continues where it stopped; steps are written in
blocks of up to ``FLUSH_SECONDS`` (``_BlockHDFBackend``), which is what an interrupted run
can lose.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import emcee
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .lsq import N_PARAMS, LsqResult, laplace_draws
from .problem import FitProblem, _glow_and_partials, ms_factor

__all__ = ["McmcSettings", "McmcResult", "run_mcmc", "glow_taylor", "log_likelihood_exact"]


@dataclass(frozen=True)
class McmcSettings:
    walkers: int = 32
    steps: int = 2000
    seed: int = 0
    chains: str | Path | None = None  # HDF5 file; resumed when it holds a run of these walkers
    progress: bool = True


@dataclass
class McmcResult:
    draws: dict  # channel -> (N, 5) samples of q = (σa, σs, atanh g, log L, κ) after burn-in, thinned
    diagnostics: dict  # channel -> acceptance, tau, burn, thin, effective samples, surrogate check
    warnings: list = field(default_factory=list)


@eqx.filter_jit
def _partials_at(geom, points):
    """(Ĝ, ∂σĜ, ∂gĜ) at each of the (K, 2) points (σt, g): (K, 3, P), one point after another."""
    def one(x):
        value, (d_st, d_g) = _glow_and_partials(geom, x)
        return jnp.stack([value, d_st, d_g]).astype(jnp.float64)

    return jax.lax.map(one, points)


def glow_taylor(geom, sigma_t: float, g: float) -> jnp.ndarray:
    """Ĝ and its first and second derivatives in (σt, g) at one point: (6, P) rows
    G, ∂σG, ∂gG, ∂σσG, ∂σgG, ∂ggG. First derivatives by forward mode; second ones by
    central differences of those (steps of 5 % in σt and 1 % of 1 − |g| in g, where the
    third derivatives make them exact to ~10⁻⁴ of the second-order term)."""
    h_s, h_g = 0.05 * sigma_t, 0.01 * (1.0 - abs(g)) + 1e-5
    pts = jnp.asarray([[sigma_t, g], [sigma_t + h_s, g], [sigma_t - h_s, g], [sigma_t, g + h_g], [sigma_t, g - h_g]],
                      jnp.float64)
    d = _partials_at(geom, pts)
    g_ss = (d[1, 1] - d[2, 1]) / (2 * h_s)
    g_sg = 0.5 * ((d[1, 2] - d[2, 2]) / (2 * h_s) + (d[3, 1] - d[4, 1]) / (2 * h_g))
    g_gg = (d[3, 2] - d[4, 2]) / (2 * h_g)
    return jnp.stack([d[0, 0], d[0, 1], d[0, 2], g_ss, g_sg, g_gg])


def _surrogate_loglike(x, taylor, centre, m, w, r, path, scale):
    """Gaussian log-likelihood (data part, scaled) at x = (σa, σs, g, log L, κ) for one walker."""
    sigma_a, sigma_s, g, log_l = x[0], x[1], x[2], x[3]
    sigma_t = sigma_a + sigma_s
    ds, dg = sigma_t * jnp.exp(x[4]) - centre[0], g - centre[1]
    glow = (taylor[0] + taylor[1] * ds + taylor[2] * dg
            + 0.5 * taylor[3] * ds * ds + taylor[4] * ds * dg + 0.5 * taylor[5] * dg * dg)
    reference, ms_terms = r  # the reference photo and the glow's multiple-scattering correction
    q = jnp.stack([sigma_a, sigma_s, jnp.arctanh(jnp.clip(g, -0.999999, 0.999999)), log_l, x[4]])
    model = jnp.exp(-sigma_t * path) * reference + sigma_s * jnp.exp(log_l) * glow * ms_factor(q, ms_terms)
    return -0.5 * jnp.sum(((m - model) * w) ** 2) / scale


@jax.jit  # (arrays only: jax.jit's dispatch, 2 ms a call less than eqx.filter_jit's, twice a step)
def _log_prob(xs, taylor, centre, m, w, r, path, scale, log_l, prior_std):
    """Log-posterior of every walker (K, 5) -> (K,); -inf outside the priors' support."""
    like = jax.vmap(_surrogate_loglike, in_axes=(0, None, None, None, None, None, None, None))(
        xs, taylor, centre, m, w, r, path, scale)
    prior = -0.5 * ((xs[:, 3] - log_l) / prior_std[0]) ** 2 - 0.5 * (xs[:, 4] / prior_std[1]) ** 2
    inside = (xs[:, 0] >= 0) & (xs[:, 1] > 0) & (jnp.abs(xs[:, 2]) < 1)
    return jnp.where(inside, like + prior, -jnp.inf)


def log_likelihood_exact(problem: FitProblem, c: int, xs: np.ndarray, w: np.ndarray, scale: float) -> np.ndarray:
    """The same log-likelihood with the renderer's Ĝ, for checking the surrogate (K,)."""
    from .lsq import _predict

    xs = np.asarray(xs, float)
    q = np.stack([xs[:, 0], xs[:, 1], np.arctanh(xs[:, 2]), xs[:, 3], xs[:, 4]], axis=-1)
    ref = tuple(jnp.asarray(np.broadcast_to(a[c], (len(xs),) + a[c].shape)) for a in problem.reference_terms)
    model = np.asarray(_predict(problem.geom, jnp.asarray(q), ref, jnp.asarray(problem.path)))
    return -0.5 * np.sum(((problem.measurement[c] - model) * w) ** 2, axis=-1) / scale


FLUSH_SECONDS = 5.0  # longest stretch of sampling an interrupted run loses


class _BlockHDFBackend(emcee.backends.HDFBackend):
    """emcee's HDFBackend with its steps written in blocks.

    emcee's opens the file for every step: 13 ms a step, 3× the cost of sampling 300 steps
    of 24 walkers on a 48×48 image (measured: 6.3 s in memory, 18.6 s with the file, 3
    channels). This one keeps the steps of up to ``FLUSH_SECONDS`` in memory and writes
    them with one opening of the file, in emcee's layout (a file either writes can resume).
    ``flush`` must follow a run (``run_mcmc`` does, also when it is interrupted)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._pending = []
        self._since = time.monotonic()

    def save_step(self, state, accepted):
        if not self._pending:  # emcee's check reads the file three times: once per block
            self._check(state, accepted)
        blobs = None if state.blobs is None else np.array(state.blobs)
        self._pending.append((np.array(state.coords), np.array(state.log_prob), blobs, np.array(accepted),
                              state.random_state))
        if time.monotonic() - self._since > FLUSH_SECONDS:
            self.flush()

    def flush(self):
        if self._pending:
            with self.open("a") as f:
                g = f[self.name]
                start, n = int(g.attrs["iteration"]), len(self._pending)
                g["chain"][start:start + n] = np.stack([p[0] for p in self._pending])
                g["log_prob"][start:start + n] = np.stack([p[1] for p in self._pending])
                if self._pending[0][2] is not None:
                    g["blobs"][start:start + n] = np.stack([p[2] for p in self._pending])
                g["accepted"][:] += np.sum([p[3] for p in self._pending], axis=0)
                for i, v in enumerate(self._pending[-1][4]):
                    g.attrs[f"random_state_{i}"] = v
                g.attrs["iteration"] = start + n
            self._pending = []
        self._since = time.monotonic()


def _backend(settings: McmcSettings, name: str, walkers: int):
    """An HDF5 backend that resumes a run of the same shape, or None (in memory)."""
    if settings.chains is None:
        return None, 0
    backend = _BlockHDFBackend(str(settings.chains), name=name)
    try:
        done = backend.iteration
        shape = backend.shape
    except (KeyError, AttributeError, OSError):
        done, shape = 0, None
    if done and shape != (walkers, N_PARAMS):
        backend.reset(walkers, N_PARAMS)
        done = 0
    elif not done:
        backend.reset(walkers, N_PARAMS)
    return backend, done


def run_mcmc(problem: FitProblem, lsq: LsqResult, settings: McmcSettings | None = None) -> McmcResult:
    """Sample every channel's posterior, starting from the Laplace approximation."""
    settings = settings or McmcSettings()
    k = max(int(settings.walkers), 8)
    rng = np.random.default_rng(settings.seed)
    path = jnp.asarray(problem.path)
    draws, diagnostics, warnings = {}, {}, []
    for c, ch in enumerate(problem.channels):
        q = lsq.q[c]
        sigma_t0, g0 = float((q[0] + q[1]) * np.exp(q[4])), float(np.tanh(q[2]))  # the glow's σt
        taylor = glow_taylor(problem.geom, sigma_t0, g0)
        scale = float(max(lsq.chi2_reduced[c], 1.0))
        w = lsq.weights[c]
        # arrays, not floats: one compilation for all channels
        args = (taylor, jnp.asarray([sigma_t0, g0]), jnp.asarray(problem.measurement[c]), jnp.asarray(w),
                tuple(jnp.asarray(a[c]) for a in problem.reference_terms), path, jnp.asarray(scale),
                jnp.asarray(problem.log_source[c]), jnp.asarray(problem.prior_std[c]))

        def log_prob(xs, args=args):
            return np.asarray(_log_prob(jnp.asarray(xs), *args))

        backend, done = _backend(settings, ch, k)
        start = None
        if done == 0:
            # Walkers from the Laplace approximation, σa reflected into the prior's support
            # (the unconstrained optimum may lie below 0; reflection keeps the spread).
            qs = laplace_draws(q, lsq.cov[c], n=k, seed=settings.seed + 101 * c, truncate=False)
            start = np.column_stack([np.abs(qs[:, 0]), qs[:, 1], np.tanh(qs[:, 2]), qs[:, 3], qs[:, 4]])
            if len(start) < k:  # a degenerate covariance: jitter about the optimum
                base = np.array([max(q[0], 0.0), q[1], np.tanh(q[2]), q[3], q[4]])
                start = base + 1e-6 * (np.abs(base) + 1e-3) * rng.standard_normal((k, N_PARAMS))
                start[:, 0] = np.abs(start[:, 0])
        sampler = emcee.EnsembleSampler(k, N_PARAMS, log_prob, vectorize=True, backend=backend)
        # Reproducible stretch moves (a resumed run continues from the stored state instead).
        sampler.random_state = np.random.RandomState(settings.seed + c).get_state()
        remaining = max(settings.steps - done, 0)
        if remaining:
            try:
                sampler.run_mcmc(start, remaining, progress=settings.progress,
                                 progress_kwargs={"desc": f"MCMC {ch}"} if settings.progress else None)
            finally:
                if backend is not None:
                    backend.flush()
        n_steps = sampler.iteration
        tau = np.asarray(sampler.get_autocorr_time(tol=0), float)
        tau = np.where(np.isfinite(tau) & (tau > 0), tau, n_steps)
        burn = int(min(np.ceil(2 * tau.max()), n_steps // 2))
        thin = max(1, int(0.5 * tau.min()))
        flat = sampler.get_chain(discard=burn, thin=thin, flat=True)
        acceptance = float(np.mean(sampler.acceptance_fraction))
        n_eff = float((n_steps - burn) * k / tau.max())
        # The surrogate against the renderer at a few posterior draws.
        # (As many draws as channels: the fit's compiled prediction serves them.)
        pick = flat[rng.choice(len(flat), size=problem.n_channels, replace=len(flat) < problem.n_channels)]
        exact = log_likelihood_exact(problem, c, pick, w, scale)
        approx = np.asarray(jax.vmap(_surrogate_loglike, in_axes=(0,) + (None,) * 7)(jnp.asarray(pick), *args[:7]))
        surrogate_error = float(np.max(np.abs(exact - approx)))
        draws[ch] = np.column_stack([flat[:, 0], flat[:, 1], np.arctanh(np.clip(flat[:, 2], -1 + 1e-12, 1 - 1e-12)),
                                     flat[:, 3], flat[:, 4]])
        diagnostics[ch] = {"walkers": k, "steps": int(n_steps), "resumed_from_step": int(done),
                           "acceptance_fraction": acceptance, "autocorrelation_time": tau.tolist(),
                           "burn_in": burn, "thin": thin, "effective_samples": n_eff,
                           "surrogate_max_abs_dloglike": surrogate_error,
                           "priors": "sigma_a, sigma_s uniform on [0, inf); g uniform on (-1, 1); "
                                     f"log L Gaussian from the reference; kappa N(0, {problem.kappa_std:g}^2)"}
        if n_steps < 50 * tau.max():
            warnings.append(f"{ch}: MCMC chains of {n_steps} steps are shorter than 50 autocorrelation times "
                            f"({50 * tau.max():.0f}): the posterior is not to be trusted; run more --steps")
        if not 0.15 <= acceptance <= 0.75:
            warnings.append(f"{ch}: MCMC acceptance fraction {acceptance:.2f} is outside [0.15, 0.75]")
        if surrogate_error > 0.5:
            warnings.append(f"{ch}: the sampler's expansion of the glow misses the renderer by "
                            f"{surrogate_error:.2f} in log-likelihood at posterior draws")
    return McmcResult(draws=draws, diagnostics=diagnostics, warnings=warnings)
