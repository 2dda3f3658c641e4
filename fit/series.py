"""Dilution series: one material photographed at several concentrations.

The dilution rule (DESIGN.md) says σa(c) = c σa,nat, σs(c) = c σs,nat and g(c) = g_nat.
Each member's fit gives a posterior of y_i = (σa, σs, g) at its concentration c_i,
approximately Gaussian with mean ŷ_i and covariance Σ_i (from its posterior draws). The
images are independent, so the joint posterior of the shared natural coefficients
θ = (σa,nat, σs,nat, g) is the product of the members' — with y_i = A_i θ,
A_i = diag(c_i, c_i, 1), the generalised least-squares estimate

    θ̂ = (Σ A_iᵀ Σ_i⁻¹ A_i)⁻¹ Σ A_iᵀ Σ_i⁻¹ ŷ_i,   cov θ̂ = (Σ A_iᵀ Σ_i⁻¹ A_i)⁻¹,

which under the Laplace approximation is the same as one joint fit of all images with
shared natural coefficients, at a fraction of the cost. Linearity is tested with
χ² = Σ r_iᵀ Σ_i⁻¹ r_i (r_i = ŷ_i − A_i θ̂) on 3(k − 1) degrees of freedom.

Single scattering makes the estimates stop scaling with c once multiple scattering adds
a noticeable part of the glow (Narasimhan et al. 2006, §5, and the note in
shared/reference): going up from the most dilute member, a member whose estimate
disagrees with the joint estimate of the members below it (a χ² p-value below 0.001 on
its three numbers), or whose fit measured more than 5 % of multiple scattering, marks the
break; the natural coefficients come from the members below it. Members fitted with the
multiple-scattering correction (``dilumen fit --multiple-scattering correct``, converged)
are judged by the linearity test alone, so that the whole series can contribute.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from model.errors import InputError
from model.estimates import MediumEstimate

__all__ = ["SeriesMember", "fit_series", "P_BREAK", "MS_BREAK"]

P_BREAK = 1e-3  # p-value below which a member disagrees with the more dilute ones
MS_BREAK = 0.05  # multiple-scattering share of the glow above which single scattering is biased


@dataclass(frozen=True)
class SeriesMember:
    estimate: MediumEstimate  # at its concentration (``fraction``)
    ms_fraction: dict | None = None  # per channel, from the fit's diagnostics
    corrected: dict | None = None  # per channel: fitted with a converged multiple-scattering correction


def _moments(est: MediumEstimate, c: int) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(est.point()[c], float)
    cov = np.cov(est.draws[c], rowvar=False)
    # a floor keeps Σ invertible when a parameter's draws are (almost) equal
    floor = (1e-6 * np.maximum(np.abs(mean), 1e-12)) ** 2
    return mean, cov + np.diag(floor)


def _gls(ys, covs, cs):
    info = np.zeros((3, 3))
    rhs = np.zeros(3)
    for y, cov, c in zip(ys, covs, cs):
        a = np.diag([c, c, 1.0])
        w = np.linalg.inv(cov)
        info += a.T @ w @ a
        rhs += a.T @ w @ y
    cov_t = np.linalg.inv(info)
    theta = cov_t @ rhs
    chi2 = 0.0
    for y, cov, c in zip(ys, covs, cs):
        r = y - np.diag([c, c, 1.0]) @ theta
        chi2 += float(r @ np.linalg.solve(cov, r))
    return theta, cov_t, chi2


def _estimate(value, std) -> dict:
    z = 1.6448536269514722
    return {"value": float(value), "std": float(std), "ci90": [float(value - z * std), float(value + z * std)]}


def fit_series(members: list[SeriesMember]) -> dict:
    """Joint natural coefficients, linearity test and break concentration per channel."""
    if len(members) < 2:
        raise InputError("series: give at least two fits of the same material at different concentrations")
    for m in members:
        if m.estimate.fraction is None:
            raise InputError(f"{m.estimate.source}: the fit has no concentration (fit it with --volume-ml)")
    channels = members[0].estimate.channels
    for m in members[1:]:
        if m.estimate.channels != channels:
            raise InputError(f"{m.estimate.source}: channels {list(m.estimate.channels)} differ from {list(channels)}")
    order = sorted(range(len(members)), key=lambda i: members[i].estimate.fraction)
    members = [members[i] for i in order]
    fractions = [float(m.estimate.fraction) for m in members]
    if len(set(fractions)) < 2:
        raise InputError("series: the fits are all at the same concentration")
    out = {"units": "1/mm", "channels": list(channels), "members": [], "natural": {}, "linearity": {},
           "warnings": []}
    for m, c in zip(members, fractions):
        out["members"].append({"source": m.estimate.source, "volume_fraction": c,
                               "concentration": m.estimate.concentration})
    for ci, ch in enumerate(channels):
        mom = [_moments(m.estimate, ci) for m in members]
        ys, covs = [y for y, _ in mom], [s for _, s in mom]
        # Walk up from the most dilute member; the first that disagrees marks the break.
        n_good = 1
        tests = [None]
        for k in range(1, len(members)):
            theta, cov_t, _ = _gls(ys[:k], covs[:k], fractions[:k])
            a = np.diag([fractions[k], fractions[k], 1.0])
            r = ys[k] - a @ theta
            s = covs[k] + a @ cov_t @ a.T
            chi2 = float(r @ np.linalg.solve(s, r))
            p = float(stats.chi2.sf(chi2, 3))
            ms = (members[k].ms_fraction or {}).get(ch)
            corrected = bool((members[k].corrected or {}).get(ch))
            tests.append({"chi2": chi2, "p": p, "multiple_scattering_fraction": ms, "corrected": corrected})
            # A member corrected for multiple scattering (fit.multiple) is judged by the
            # linearity test alone: its share of multiple scattering is accounted for.
            if p < P_BREAK or (ms is not None and ms > MS_BREAK and not corrected):
                break
            n_good = k + 1
        theta, cov_t, chi2 = _gls(ys[:n_good], covs[:n_good], fractions[:n_good])
        _, _, chi2_all = _gls(ys, covs, fractions)
        dof_all = 3 * (len(members) - 1)
        std = np.sqrt(np.diag(cov_t))
        out["natural"][ch] = {"sigma_a": _estimate(theta[0], std[0]), "sigma_s": _estimate(theta[1], std[1]),
                              "sigma_t": _estimate(theta[0] + theta[1],
                                                   np.sqrt(cov_t[0, 0] + cov_t[1, 1] + 2 * cov_t[0, 1])),
                              "g": _estimate(theta[2], std[2])}
        broken = n_good < len(members)
        out["linearity"][ch] = {
            "members_used": n_good, "chi2_used": chi2, "dof_used": 3 * (n_good - 1),
            "p_used": float(stats.chi2.sf(chi2, 3 * (n_good - 1))) if n_good > 1 else None,
            "chi2_all": chi2_all, "dof_all": dof_all, "p_all": float(stats.chi2.sf(chi2_all, dof_all)),
            "breaks_above_fraction": fractions[n_good - 1] if broken else None,
            "first_failing_fraction": fractions[n_good] if broken else None,
            "tests": tests,
            "natural_per_member": [{"sigma_a": float(y[0] / c), "sigma_s": float(y[1] / c), "g": float(y[2]),
                                    "sigma_s_std": float(np.sqrt(s[1, 1]) / c), "g_std": float(np.sqrt(s[2, 2]))}
                                   for y, s, c in zip(ys, covs, fractions)],
        }
        if broken:
            why = tests[n_good]
            reason = (f"multiple scattering {100 * why['multiple_scattering_fraction']:.1f}% of the glow"
                      if why["multiple_scattering_fraction"] is not None and not why["corrected"]
                      and why["multiple_scattering_fraction"] > MS_BREAK else f"p = {why['p']:.2g}")
            out["warnings"].append(
                f"{ch}: the estimates stop scaling with concentration above volume fraction "
                f"{fractions[n_good - 1]:.3g} (the member at {fractions[n_good]:.3g} disagrees with the more dilute "
                f"ones: {reason}); natural coefficients from the {n_good} most dilute members")
    return out


def plot_series(result: dict, path) -> None:
    """σs/c and g against concentration per channel, with the joint estimate's band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    channels = result["channels"]
    fractions = np.array([m["volume_fraction"] for m in result["members"]])
    fig, axes = plt.subplots(2, len(channels), figsize=(3.6 * len(channels), 6), squeeze=False)
    for c, ch in enumerate(channels):
        lin = result["linearity"][ch]
        per = lin["natural_per_member"]
        used = np.arange(len(per)) < lin["members_used"]
        for row, key in ((0, "sigma_s"), (1, "g")):
            ax = axes[row, c]
            y = np.array([p[key] for p in per])
            e = np.array([p[f"{key}_std"] for p in per])
            ax.errorbar(fractions[used], y[used], e[used], fmt="o", ms=4, label="used")
            if np.any(~used):
                ax.errorbar(fractions[~used], y[~used], e[~used], fmt="x", ms=5, color="C3", label="beyond the break")
            est = result["natural"][ch][key]
            ax.axhspan(est["ci90"][0], est["ci90"][1], color="C0", alpha=0.2, label="joint, 90 %")
            ax.axhline(est["value"], color="C0", lw=1)
            ax.set_xscale("log")
            ax.set_xlabel("volume fraction")
            ax.set_ylabel("natural σs (1/mm)" if key == "sigma_s" else "g")
            ax.set_title(ch)
            if row == 0 and c == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
