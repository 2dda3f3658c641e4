"""Phase functions: normalisation, mean cosine, mixtures, the azimuthal closed form."""

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import ellipe as scipy_ellipe

import model  # noqa: F401  (enables float64)
from model.phase import (
    ellipe,
    hg_azimuthal_integral,
    mixture_mean_cosine,
    phase_hg,
    phase_hg_mixture,
)

G_VALUES = [-0.9, -0.5, 0.0, 0.3, 0.7, 0.9, 0.95, 0.99]


def _sphere_moment(f, power):
    # ∫ f(μ) μ^k dω = 2π ∫_{-1}^{1} f(μ) μ^k dμ, split where a sharp lobe sits.
    val, _ = quad(lambda mu: 2 * np.pi * float(f(mu)) * mu**power, -1, 1, points=[0.9, 0.99, 0.999, -0.9, -0.99],
                  limit=400, epsabs=1e-13, epsrel=1e-11)
    return val


@pytest.mark.parametrize("g", G_VALUES)
def test_hg_normalised_with_mean_cosine_g(g):
    assert _sphere_moment(lambda mu: phase_hg(mu, g), 0) == pytest.approx(1.0, abs=1e-9)
    assert _sphere_moment(lambda mu: phase_hg(mu, g), 1) == pytest.approx(g, abs=1e-9)


def test_hg_isotropic_value_and_reciprocity():
    assert float(phase_hg(0.3, 0.0)) == pytest.approx(1 / (4 * np.pi), rel=1e-14)
    # p(μ; g) = p(−μ; −g): reversing both directions of a path.
    mu = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(np.asarray(phase_hg(mu, 0.7)), np.asarray(phase_hg(-mu, -0.7)), rtol=1e-13)


@pytest.mark.parametrize("weights,gs", [([0.7, 0.3], [0.93, 0.2]), ([0.5, 0.25, 0.25], [0.95, -0.4, 0.5])])
def test_mixture_normalised_with_weighted_mean_cosine(weights, gs):
    w = np.array(weights)
    g = np.array(gs)
    f = lambda mu: phase_hg_mixture(mu, w, g)  # noqa: E731
    assert _sphere_moment(f, 0) == pytest.approx(1.0, abs=1e-9)
    assert _sphere_moment(f, 1) == pytest.approx(float(np.sum(w * g)), abs=1e-9)
    assert float(mixture_mean_cosine(w, g)) == pytest.approx(float(np.sum(w * g)))


def test_ellipe_matches_scipy():
    m = np.concatenate([np.linspace(0, 1, 2001), 1 - np.logspace(-14, -1, 200)])
    np.testing.assert_allclose(np.asarray(ellipe(m)), scipy_ellipe(m), atol=3e-8)


@pytest.mark.parametrize("beta,psi,g", [(0.1, 0.3, 0.9), (0.5, 0.5, 0.95), (1.2, 0.2, -0.5), (0.3, 2.0, 0.0),
                                        (0.05, 0.051, 0.99), (1.5, 3.0, 0.6), (0.7, 2.5, -0.8)])
def test_azimuthal_integral_closed_form(beta, psi, g):
    def integrand(phi):
        mu = np.cos(beta) * np.cos(psi) + np.sin(beta) * np.sin(psi) * np.cos(phi)
        return float(phase_hg(mu, g))

    numeric, _ = quad(integrand, 0, 2 * np.pi, points=[np.pi], limit=500, epsabs=0, epsrel=1e-12)
    assert float(hg_azimuthal_integral(beta, psi, g)) == pytest.approx(numeric, rel=1e-7)
