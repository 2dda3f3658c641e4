"""fit.json (DESIGN.md, "Fit result"): estimates with std and 90 % intervals per channel,
diagnostics, warnings, and the natural-concentration coefficients when the amount of
material is known (σ scales with the volume fraction c = volume_ml / total_ml; g does not).
"""

from __future__ import annotations

import numpy as np

from .lsq import LsqResult, bulb_transmittance, laplace_draws, summarize_q
from .problem import FitProblem

__all__ = ["fit_summary", "natural_estimates", "posterior_samples", "physical_draws", "CHI2_WARN", "MS_WARN"]

CHI2_WARN = 2.0  # reduced χ² above which the model misses something the noise does not explain
BULB_DRIFT = 0.02  # the bulb's power and the exposure may differ this much (relative) between the two photographs
MS_WARN = 0.05  # multiple-scattering share of the glow above which single scattering is not enough
GAIN_WARN = 0.5  # fixed-point gain of the correction above which the fit says so (fit.multiple.fixed_point_gain)
# the Monte Carlo ratio correction scaled with σs was shown at 20-25 %, failed at 100-300 %;
# beyond this the fit takes the regime where multiple scattering dominates (fit.multiple)
MS_CORRECTABLE = 0.5


def natural_estimates(estimates: dict, concentration: float) -> dict:
    """Scale σa, σs, σt (value, std, interval) by 1/c; g unchanged."""
    out = {}
    for ch, est in estimates.items():
        out[ch] = {}
        for key, v in est.items():
            k = 1.0 if key == "g" else 1.0 / concentration
            out[ch][key] = {"value": v["value"] * k, "std": v["std"] * k, "ci90": [x * k for x in v["ci90"]]}
    return out


def posterior_samples(problem: FitProblem, lsq: LsqResult, mcmc=None, seed: int = 0) -> dict:
    """Per channel (N, 5) draws of q = (σa, σs, atanh g, log L, κ): the MCMC chains when there are
    any, otherwise the Laplace approximation (Gaussian about the least-squares point)."""
    if mcmc is not None:
        return dict(mcmc.draws)
    return {ch: laplace_draws(lsq.q[c], lsq.cov[c], seed=seed + c, truncate=False)
            for c, ch in enumerate(problem.channels)}


def physical_draws(samples: dict) -> dict:
    """(N, 3) draws of (σa, σs, g) per channel from draws of q, σa censored at 0 (a medium
    to propagate must absorb ≥ 0; the Laplace draws of the unconstrained estimator may
    not)."""
    return {ch: np.stack([np.maximum(q[:, 0], 0.0), q[:, 1], np.tanh(q[:, 2])], axis=-1) for ch, q in samples.items()}


def _relative_std(summary: dict) -> float:
    """An estimate's std over its value (inf where the value is not positive)."""
    return summary["std"] / summary["value"] if summary["value"] > 0 else float("inf")


def fit_summary(problem: FitProblem, lsq: LsqResult, draws: dict | None = None, method: str = "laplace",
                ms_fraction: dict | None = None, concentration: dict | None = None, seed: int = 0,
                mcmc=None, correction: dict | None = None) -> tuple[dict, list]:
    """The fit.json dictionary and its warnings.

    ``draws``: per channel (N, 5) posterior samples of q = (σa, σs, atanh g, log L, κ) from
    MCMC; without them the Laplace approximation is sampled. ``mcmc``: a fit.mcmc.McmcResult,
    whose draws are then summarised (method "emcee") and whose diagnostics and warnings
    join the fit's. ``correction``: per channel, fit.multiple.correction_summary of a fit
    corrected for multiple scattering (``lsq`` is then that fit).
    """
    if mcmc is not None:
        draws, method = mcmc.draws, "emcee"
    laplace = draws is None
    samples = posterior_samples(problem, lsq, seed=seed) if laplace else draws
    phys = physical_draws(samples)
    estimates, diagnostics, warnings, covariance = {}, {}, [], {}
    transmittance, transmittance_std = bulb_transmittance(problem)
    for c, ch in enumerate(problem.channels):
        # the Laplace summary is centred on the least-squares point, an MCMC one on the median
        est = summarize_q(samples[ch], lsq.q[c] if laplace else None)
        if laplace:
            # σa's interval is the unconstrained estimator's, clipped at 0 (it holds a truth
            # ≥ 0 exactly as often as the unclipped one, 90 %, and holds 0 whenever the data
            # cannot exclude it), its upper end at least that of the Gaussian truncated to
            # σa ≥ 0, so that it never collapses to [0, 0] when the optimum lies below 0.
            truncated = summarize_q(laplace_draws(lsq.q[c], lsq.cov[c], seed=seed + c))["sigma_a"]
            est["sigma_a"]["ci90"][1] = max(est["sigma_a"]["ci90"][1], truncated["ci90"][1])
        estimates[ch] = est
        covariance[ch] = {"params": ["sigma_a", "sigma_s", "g"], "matrix": np.cov(phys[ch], rowvar=False).tolist()}
        q = lsq.q[c]
        g = float(np.tanh(q[2]))
        kappa, kappa_std = float(q[4]), float(np.sqrt(max(lsq.cov[c][4, 4], 0.0)))
        at_bounds = []
        if abs(g) > 0.995:
            at_bounds.append("g")
        if q[1] <= 1e-12:
            at_bounds.append("sigma_s")
        diag = {"converged": bool(lsq.converged[c]), "steps": int(lsq.steps[c]),
                "chi2_reduced": float(lsq.chi2_reduced[c]), "pixels": int(lsq.n_pixels[c]),
                "chi2_reduced_stated_variance": float(lsq.chi2_reduced_stated[c]),
                "excess_noise_reweighted": bool(np.any(lsq.excess_noise[c] > 0)),
                "covariance_scaled_by": float(max(lsq.chi2_reduced[c], 1.0)),
                "source_radiance": float(np.exp(q[3])), "at_bounds": at_bounds,
                # the glow's fall-off as an extinction, over the bulb's σt (1 for single scattering)
                "glow_extinction_ratio": {"value": float(np.exp(kappa)), "std": float(np.exp(kappa) * kappa_std)},
                "multiple_scattering_fraction": None if ms_fraction is None else ms_fraction.get(ch)}
        t, t_std = transmittance[c], transmittance_std[c]
        diag["bulb_transmittance"] = None if np.isnan(t) else {"value": float(t), "std": float(t_std)}
        diagnostics[ch] = diag
        if t > 1 + BULB_DRIFT + 3 * t_std:
            warnings.append(f"{ch}: the bulb is {t:.3f}x as bright in the measurement as in the reference "
                            f"(+/- {t_std:.2g}), where a medium can only dim it: are the two photographs swapped, or "
                            f"did the bulb's power or the exposure change between them?")
        if not diag["converged"]:
            warnings.append(f"{ch}: the least-squares fit did not converge in {diag['steps']} steps")
        if diag["excess_noise_reweighted"] and diag["chi2_reduced_stated_variance"] > CHI2_WARN:
            warnings.append(f"{ch}: the residuals scatter {np.sqrt(diag['chi2_reduced_stated_variance']):.1f}x more "
                            f"than the stated variances allow (reduced chi-square "
                            f"{diag['chi2_reduced_stated_variance']:.1f}): pixels were reweighted by the noise the "
                            f"residuals show (Monte Carlo noise of synthetic photographs, an optimistic noise "
                            f"model, or structure the model misses: look at the residual image)")
        if diag["chi2_reduced"] > CHI2_WARN:
            warnings.append(f"{ch}: reduced chi-square {diag['chi2_reduced']:.2f}: the model misses structure the "
                            f"noise does not explain; uncertainties scaled by {np.sqrt(diag['chi2_reduced']):.2f}")
        if at_bounds:
            warnings.append(f"{ch}: parameters at their bounds: {', '.join(at_bounds)}")
        sa = est["sigma_a"]
        if sa["ci90"][0] <= 0.05 * max(sa["ci90"][1], 1e-300) or sa["value"] < 1.645 * sa["std"]:
            warnings.append(f"{ch}: sigma_a cannot be told apart from 0 (90% interval {sa['ci90'][0]:.3g} to "
                            f"{sa['ci90'][1]:.3g} 1/mm): read it as an upper limit")
        st = est["sigma_t"]
        if q[0] + q[1] < 1.645 * st["std"]:  # the unconstrained σt, not the clipped one
            warnings.append(f"{ch}: sigma_t cannot be told apart from 0 (unconstrained optimum {q[0] + q[1]:.3g} "
                            f"+/- {st['std']:.2g} 1/mm): the bulb's attenuation and the glow on its image trade "
                            f"off, so sigma_t and sigma_a are not measured and their intervals do not hold (on a "
                            f"Monte Carlo photo of lowfat milk at 0.86 ml in 23 l, 64x64, sigma_t came out 0 "
                            f"against 4.9e-4); add material or put more pixels on the bulb")
        if abs(kappa) > 3 * kappa_std and abs(kappa) > 0.1:
            cause = ("the correction for multiple scattering does not account for all of its shape" if correction
                     is not None else "light the single-scattering model does not hold (multiple scattering) shapes it")
            warnings.append(f"{ch}: the glow falls off as if the extinction were {np.exp(kappa):.2f}x the bulb's "
                            f"(+/- {np.exp(kappa) * kappa_std:.2f}): {cause}; sigma_t is measured from the bulb's "
                            f"attenuation")
        ms = diag["multiple_scattering_fraction"]
        rel_sigma_s = _relative_std(est["sigma_s"])
        if correction is not None:
            corr = correction[ch]
            diag["multiple_scattering_correction"] = corr
            diag["multiple_scattering_fraction"] = ms = corr["multiple_scattering_fraction"]
            if ms is not None and ms < MS_WARN:
                warnings.append(f"{ch}: multiple scattering adds only {100 * ms:.1f}% to the glow: the correction "
                                f"(and its Monte Carlo noise) may cost more than it removes; the single-scattering "
                                f"estimate is in the diagnostics (on Monte Carlo photos at 1-2 %, sigma_s came "
                                f"out up to 2.3 % worse corrected, sigma_t the same)")
            if not corr["converged"]:
                warnings.append(f"{ch}: the multiple-scattering correction did not converge in {corr['iterations']} "
                                f"iterations (last move {corr['moved_std'][-1]:.2f} std): the estimates are the last "
                                f"iterate's")
            if ms is not None and ms > MS_CORRECTABLE and corr.get("dominant_multiple_scattering"):
                warnings.append(f"{ch}: multiple scattering adds {100 * ms:.0f}% to the single-scattered glow: fitted "
                                f"where it dominates (the renderer's derivative tallies for its slopes, kappa 0, "
                                f"sigma_a >= 0; on Monte Carlo photos of milk at 98-304% sigma_s and sigma_t came out "
                                f"within 2% (six of lowfat milk), at 40-71% within 3.6% (six), and on Mitsuba 3's of "
                                f"lowfat milk within 0.8% over two correction seeds, in 2.5 minutes per 64x64 image "
                                f"on 2 cores)")
            elif ms is not None and ms > MS_CORRECTABLE:
                warnings.append(f"{ch}: multiple scattering adds {100 * ms:.0f}% to the single-scattered glow: "
                                f"the correction with sigma_s's scaling, shown at 20-25%, fails beyond "
                                f"~{100 * MS_CORRECTABLE:.0f}% (on Monte Carlo photos of milk at 100-300% sigma_s came "
                                f"out -17 to +22% off over correction seeds, with a std of 7-58%: there the fit follows "
                                f"the correction's map rather than the photograph); let the quick look choose the "
                                f"regime where it dominates, or dilute (dilumen plan)")
            if corr.get("start") == "neighbouring channel":
                single = corr["single_scattering"]
                warnings.append(f"{ch}: the single-scattering fit absorbs negatively (sigma_t {single['sigma_t']:.3g} "
                                f"below sigma_s {single['sigma_s']:.3g} 1/mm, g {single['g']:.2f}): a minimum of "
                                f"the wrong model, so the correction started this channel from the albedo and g "
                                f"(and, without the bulb's attenuation, sigma_t) of its neighbour "
                                f"(fit.multiple.borrowed_start)")
            gain = corr.get("fixed_point_gain")
            if gain is not None and gain > GAIN_WARN:
                infl = corr["std_inflation"]
                warnings.append(f"{ch}: the corrected fit follows the correction's map with a gain of {gain:.2f} "
                                f"(1: it follows it wholly), so the photograph pins the fixed point only "
                                f"weakly: the stds are those of the fixed point, {infl['sigma_s']:.1f}x (sigma_s), "
                                f"{infl['sigma_t']:.1f}x (sigma_t) and {infl['g']:.1f}x (g) those of one fit")
            # The correction's own noise: when it is most of the error, more paths pay.
            for name in ("sigma_s", "sigma_t"):
                total, mc = est[name]["std"], corr["monte_carlo_std"][name]
                if total > 0 and mc > 0.7 * total:
                    warnings.append(f"{ch}: the Monte Carlo noise of the multiple-scattering correction is "
                                    f"{100 * mc / total:.0f}% of the std of {name}: raise --ms-spp (its variance "
                                    f"falls as 1/spp)")
                    break
        elif ms is not None and ms > MS_WARN:
            warnings.append(f"{ch}: multiple scattering adds {100 * ms:.1f}% to the single-scattered glow at the "
                            f"fitted parameters (above {100 * MS_WARN:.0f}%): the single-scattering estimates are "
                            f"biased; dilute further or correct for it")
        elif ms is not None and ms > rel_sigma_s:
            # Below MS_WARN the bias can still exceed the error bar: it is about the share
            # itself (σs low, with g), so it counts once the share passes σs's relative std.
            warnings.append(f"{ch}: multiple scattering adds {100 * ms:.1f}% to the single-scattered glow, more "
                            f"than sigma_s's relative std ({100 * rel_sigma_s:.1f}%): the "
                            f"single-scattering estimates are biased by about that much (on Monte Carlo photos at "
                            f"0.8-1.6%, 128x128, sigma_s came out up to 2% low and g up to 0.004 low, beyond their "
                            f"stds; with single scattering alone rendered, within 0.4%); --multiple-scattering "
                            f"correct removes the bias, its Monte Carlo noise joining the std")
    if mcmc is not None:
        for ch, diag in mcmc.diagnostics.items():
            diagnostics[ch]["mcmc"] = diag
        warnings.extend(mcmc.warnings)
        if correction is not None and not all(c.get("mcmc_draws_widened") for c in correction.values()):
            # emcee samples the last corrected fit's posterior, its map held fixed
            warnings.append("the MCMC intervals hold the photograph's noise at the last correction's map only: "
                            "the correction's Monte Carlo noise and the fixed point's gain "
                            "(multiple_scattering_correction in the diagnostics) widen them "
                            "(fit.multiple.widen_draws); the Laplace intervals carry both")
    out = {"units": "1/mm", "channels": list(problem.channels), "method": method,
           "concentration": concentration, "estimates": estimates, "covariance": covariance,
           "diagnostics": diagnostics, "warnings": warnings}
    if concentration is not None:
        out["natural"] = natural_estimates(estimates, concentration["volume_ml"] / concentration["total_ml"])
    return out, warnings
